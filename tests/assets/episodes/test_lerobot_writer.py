"""The streaming LeRobot writer against LeRobot's own ``save_episode`` writer, on real episodes."""

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from assets.episodes.ingest import IngestConfig, gate_and_sync, ingest
from assets.episodes.lerobot_writer import (
    DatasetWriteError,
    LeRobotApiWriter,
    RobotDatasetWriter,
    make_writer,
    tick_frames,
    write_robot_dataset,
)
from assets.readers.sources import read_source


@pytest.fixture(scope="module")
def episodes(tiny_dataset):
    """The kept episodes of the tiny profile's robot with the most of them."""
    by_robot: dict[str, list] = {}
    for p in sorted(tiny_dataset.rglob("*.mcap")):
        for ep in gate_and_sync(read_source(p).episodes, IngestConfig())[0]:
            by_robot.setdefault(ep.raw.robot, []).append(ep)
    robot = max(by_robot, key=lambda r: len(by_robot[r]))
    assert len(by_robot[robot]) >= 2
    return robot, by_robot[robot]


@pytest.fixture(scope="module")
def both(episodes, tmp_path_factory):
    robot, eps = episodes
    out = {}
    for name in ("stream", "lerobot"):
        root = tmp_path_factory.mktemp(name)
        write_robot_dataset(eps, root, robot, writer=name)
        out[name] = root / robot
    return robot, eps, out


def _table(root: Path, sub: str):
    import pyarrow as pa

    return pa.concat_tables([pq.read_table(f) for f in sorted((root / sub).rglob("*.parquet"))])


def test_frame_table_is_identical_to_lerobots_own(both):
    _, _, d = both
    fast, ref = _table(d["stream"], "data"), _table(d["lerobot"], "data")
    assert fast.schema.equals(ref.schema)
    hf = [json.loads(t.schema.metadata[b"huggingface"]) for t in (fast, ref)]
    assert hf[0]["info"] == hf[1]["info"]  # LeRobot's also carries a random HF `datasets` fingerprint
    assert fast.num_rows == ref.num_rows
    for name in ref.column_names:
        assert fast.column(name).equals(ref.column(name)), name


def test_episode_metadata_info_and_tasks_match_lerobots_own(both):
    _, eps, d = both
    fast, ref = _table(d["stream"], "meta/episodes").to_pylist(), _table(d["lerobot"], "meta/episodes").to_pylist()
    data = _table(d["stream"], "data").to_pydict()
    assert [list(r) for r in fast] == [list(r) for r in ref]  # same columns in the same order
    for f, r in zip(fast, ref, strict=True):
        rows = slice(f["dataset_from_index"], f["dataset_to_index"])
        for k, rv in r.items():
            if k.startswith("videos/") and k.endswith("timestamp"):
                assert f[k] == pytest.approx(rv, abs=1e-6), k
            elif k.startswith("stats/") and not k.endswith("/count"):
                feature, stat = k[len("stats/") :].rsplit("/", 1)
                got, want = np.asarray(f[k], float), np.asarray(rv, float)
                if "images" in k:
                    assert np.abs(got - want).max() <= (0.05 if stat.startswith("q") else 0.01), k
                    continue
                x = np.asarray(data[feature][rows], dtype=np.float64).reshape(rows.stop - rows.start, -1)
                exact = (
                    np.quantile(x, int(stat[1:]) / 100, axis=0)
                    if stat.startswith("q")
                    else getattr(np, stat)(x, axis=0)
                )
                np.testing.assert_allclose(got, exact, rtol=1e-6, atol=1e-9, err_msg=k)  # ours are exact
                lo, hi = x.min(axis=0), x.max(axis=0)
                if stat.startswith("q"):
                    # LeRobot reads quantiles off 5000-bin histograms: on a few dozen samples they can sit
                    # far from the exact ones (a q01 at the minimum here), but inside the data's range.
                    assert np.all((want >= lo - 1e-6) & (want <= hi + 1e-6)), k
                else:  # the rest agree up to LeRobot's float32 sums
                    assert np.all(np.abs(got - want) <= 1e-4 * np.maximum(1.0, hi - lo)), k
            else:
                assert f[k] == rv, k
    fi, ri = (json.loads((d[n] / "meta/info.json").read_text()) for n in ("stream", "lerobot"))
    assert fi == ri
    assert pq.read_table(d["stream"] / "meta/tasks.parquet").equals(pq.read_table(d["lerobot"] / "meta/tasks.parquet"))
    fs, rs = (json.loads((d[n] / "meta/stats.json").read_text()) for n in ("stream", "lerobot"))
    assert fs.keys() == rs.keys()
    for key in rs:
        for stat in ("min", "max", "mean", "count"):
            atol = 5e-3 if "images" in key else 1e-6  # LeRobot's image sums are float32 histograms
            np.testing.assert_allclose(fs[key][stat], rs[key][stat], rtol=1e-5, atol=atol, err_msg=f"{key}/{stat}")
    assert fi["total_frames"] == sum(e.n_ticks for e in eps)


def test_lerobot_reads_the_same_frames_from_both(both):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    robot, eps, d = both
    fast = LeRobotDataset(f"xembody/{robot}", root=d["stream"], video_backend="pyav")
    ref = LeRobotDataset(f"xembody/{robot}", root=d["lerobot"], video_backend="pyav")
    assert len(fast) == len(ref) == sum(e.n_ticks for e in eps)
    starts = np.cumsum([0] + [e.n_ticks for e in eps])
    for i in sorted({0, 1, *starts[1:-1].tolist(), *(starts[1:] - 1).tolist(), len(ref) // 2}):
        a, b = fast[int(i)], ref[int(i)]
        assert int(a["episode_index"]) == int(b["episode_index"]) and float(a["timestamp"]) == float(b["timestamp"])
        np.testing.assert_array_equal(a["action"].numpy(), b["action"].numpy())
        img_a, img_b = a["observation.images.rgb"].numpy(), b["observation.images.rgb"].numpy()
        assert img_a.shape == img_b.shape and np.abs(img_a - img_b).mean() < 0.03, i  # two lossy encodes


def test_every_episode_starts_on_a_keyframe(both):
    import av

    _, eps, d = both
    video = next((d["stream"] / "videos").rglob("*.mp4"))
    with av.open(str(video)) as c:
        keys = [p.is_keyframe for p in c.demux(video=0) if p.size]
    starts = np.cumsum([0] + [e.n_ticks for e in eps])[:-1]
    assert len(keys) == sum(e.n_ticks for e in eps) and all(keys[s] for s in starts)


def test_files_roll_over_and_lerobot_reads_across_them(episodes, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    robot, eps = episodes
    w = RobotDatasetWriter(tmp_path, robot, data_files_size_in_mb=1e-6, video_files_size_in_mb=1e-6)
    order = [eps[0], eps[1], eps[0], eps[1]]
    for ep in order:
        w.add(ep)
    w.close()
    root = tmp_path / robot
    assert len(list((root / "data").rglob("*.parquet"))) == 4
    # A video file ends at the first episode start after its packets pass the limit; the encoder
    # hands packets back a few frames late, so the first file may hold two episodes.
    assert len(list((root / "videos").rglob("*.mp4"))) >= 2
    episodes = pq.read_table(next((root / "meta/episodes").rglob("*.parquet"))).to_pylist()
    assert episodes[-1]["videos/observation.images.rgb/file_index"] >= 1
    ds = LeRobotDataset(f"xembody/{robot}", root=root, video_backend="pyav")
    n0, n1 = eps[0].n_ticks, eps[1].n_ticks
    assert len(ds) == sum(e.n_ticks for e in order)
    first, third = ds[0], ds[n0 + n1]  # the same source episode, from the first file and a later one
    assert int(third["episode_index"]) == 2
    np.testing.assert_array_equal(first["observation.state"].numpy(), third["observation.state"].numpy())
    assert np.abs(first["observation.images.rgb"].numpy() - third["observation.images.rgb"].numpy()).max() < 1e-6


def test_a_failure_mid_episode_abandons_the_dataset(episodes, tmp_path, monkeypatch):
    from assets.episodes import video_stream

    robot, eps = episodes
    src = tmp_path / "in"
    src.mkdir()
    for ep in eps:
        (src / ep.raw.source.name).write_bytes(ep.raw.source.read_bytes())
    real, calls = video_stream.VideoStreamWriter.write, {"n": 0}

    def failing(self, frame):
        calls["n"] += 1
        if calls["n"] == eps[0].n_ticks + 3:  # part-way through the second episode
            raise OSError("disk full")
        real(self, frame)

    monkeypatch.setattr(video_stream.VideoStreamWriter, "write", failing)
    with pytest.raises(DatasetWriteError, match="disk full"):
        ingest([src], tmp_path / "out")
    assert not (tmp_path / "out" / "lerobot" / robot).exists()
    assert not list((tmp_path / "out" / "lerobot").glob(".*tmp*"))  # the build folder is gone too


def test_tick_frames_hold_the_latest_frame():
    assert tick_frames(np.array([-1, -1, 0, -1, 1, -1])).tolist() == [0, 0, 0, 0, 1, 1]
    assert tick_frames(np.array([-1, -1])) is None


def test_image_datasets_and_the_reference_go_through_lerobots_writer(tmp_path):
    assert isinstance(make_writer(tmp_path, "a", use_videos=False), LeRobotApiWriter)
    assert isinstance(make_writer(tmp_path, "b", writer="lerobot"), LeRobotApiWriter)
    assert isinstance(make_writer(tmp_path, "c"), RobotDatasetWriter)
    with pytest.raises(ValueError, match="unknown dataset writer"):
        IngestConfig(writer="fast")


def test_rewriting_the_same_episodes_gives_the_same_bytes(episodes, both, tmp_path):
    import hashlib

    robot, eps = episodes
    write_robot_dataset(eps, tmp_path, robot)

    def digest(root: Path) -> dict:
        return {
            str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*"))
            if p.is_file()
        }

    assert digest(tmp_path / robot) == digest(both[2]["stream"])


def test_decoding_one_episode_of_a_shared_video_file_seeks_to_it(both):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from assets.episodes.frames import FrameDecodeError, decode_video_frames

    robot, eps, d = both
    root = d["stream"]
    rows = pq.read_table(next((root / "meta/episodes").rglob("*.parquet"))).to_pylist()
    last = rows[-1]
    video = next((root / "videos").rglob("*.mp4"))
    fps = json.loads((root / "meta/info.json").read_text())["fps"]
    first = int(round(last["videos/observation.images.rgb/from_timestamp"] * fps))
    idx = list(range(first, first + last["length"]))
    frames = decode_video_frames(video, idx)
    assert len(frames) == last["length"] and frames[0].shape[2] == 3
    ds = LeRobotDataset(f"xembody/{robot}", root=root, video_backend="pyav")
    for j in (0, last["length"] - 1):
        ref = ds[last["dataset_from_index"] + j]["observation.images.rgb"].numpy().transpose(1, 2, 0) * 255
        assert np.abs(frames[j].astype(float) - ref).mean() < 1.0  # the same decoded frame
    with pytest.raises(FrameDecodeError, match="needs frame"):
        decode_video_frames(video, [idx[-1] + 5])


def test_lerobots_streaming_encoding_writes_the_same_frame_table(episodes, both, tmp_path):
    """The configuration bench_ingest.py times as LeRobot's fastest gives the same dataset."""
    robot, eps = episodes
    w = LeRobotApiWriter(tmp_path, robot, streaming_encoding=True, encoder_threads=1)
    for ep in eps:
        w.add(ep)
    w.close()
    fast, ref = _table(both[2]["stream"], "data"), _table(tmp_path / robot, "data")
    assert fast.schema.equals(ref.schema) and all(fast.column(n).equals(ref.column(n)) for n in ref.column_names)
    info = [json.loads((d / "meta/info.json").read_text()) for d in (both[2]["stream"], tmp_path / robot)]
    assert info[0] == info[1]


def test_another_lerobot_version_is_refused_with_both_versions_named(tmp_path, monkeypatch, request):
    import importlib.metadata

    from assets.episodes import lerobot_compat

    real = importlib.metadata.version
    monkeypatch.setattr(importlib.metadata, "version", lambda name: "0.7.0" if name == "lerobot" else real(name))
    lerobot_compat.installed_lerobot_version.cache_clear()
    request.addfinalizer(lerobot_compat.installed_lerobot_version.cache_clear)  # forget the pretend version
    with pytest.raises(lerobot_compat.LeRobotVersionError) as err:
        make_writer(tmp_path, "ur5")
    msg = str(err.value)
    assert "lerobot_compat.py" in msg and "found lerobot 0.7.0" in msg
    assert f"supports only lerobot {lerobot_compat.SUPPORTED_LEROBOT}" in msg and "_save_episode_metadata" in msg
    assert not list(tmp_path.iterdir())  # refused before any build folder was made
    with pytest.raises(lerobot_compat.LeRobotVersionError, match="0.7.0"):
        lerobot_compat.EpisodeMetadataInternals(object())
    assert isinstance(make_writer(tmp_path, "ur5", writer="lerobot"), LeRobotApiWriter)  # public API only


def test_the_pinned_lerobot_has_the_private_members_the_adapter_uses(tmp_path):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    from assets.episodes.lerobot_compat import (
        SUPPORTED_LEROBOT,
        EpisodeMetadataInternals,
        LeRobotVersionError,
        require_supported_lerobot,
    )

    assert require_supported_lerobot() == SUPPORTED_LEROBOT
    meta = LeRobotDatasetMetadata.create("xembody/t", fps=10, features={}, root=tmp_path / "t", use_videos=False)
    EpisodeMetadataInternals(meta).discard_buffered_rows()  # present, and callable
    with pytest.raises(LeRobotVersionError, match="has no _save_episode_metadata"):
        EpisodeMetadataInternals(object.__new__(type("Meta", (), {})))


def test_stale_build_folders_are_the_ones_a_build_makes(tmp_path):
    from assets.episodes.publish import BuildFolder, publish_folder, remove_stale_builds

    kept, left = BuildFolder(tmp_path, "ur5"), BuildFolder(tmp_path, "xarm7")
    kept.path.mkdir()
    (kept.path / "x").write_text("1")
    publish_folder(kept.path, kept.final)
    left.path.mkdir()
    assert (tmp_path / "ur5" / "x").read_text() == "1"
    # the published build's (now empty) hidden parent and an unfinished one: both are leftovers
    assert set(remove_stale_builds(tmp_path)) == {left.path.parent.name, kept.path.parent.name}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ur5"]


def test_sidecar_lines_name_the_file_they_cannot_read(tmp_path):
    from assets.episodes.sidecars import EPISODES_FILE, read_episode_labels, read_episode_meta

    (tmp_path / "meta").mkdir()
    (tmp_path / EPISODES_FILE).write_text('{"episode_index": 0}\n{broken\n')
    with pytest.raises(ValueError, match=r"xembody_episodes.jsonl: line 2 is not JSON"):
        read_episode_meta(tmp_path)
    assert read_episode_labels(tmp_path) == {}
